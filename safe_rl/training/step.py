"""One batched training step on plain tensors: act → constrained env step → learn → bookkeeping → reset.

A step owns no arithmetic of its own: the transition is the env's
(:class:`~safe_rl.envs.tensor_step.ConstrainedStep`: the transforms' and the env's tensor
methods, in TorchRL's order), the update is the loss module's ``update`` (through the agent),
the reset is the env's ``reset_tensors``, the next action the exploration module's. What the
step adds is the order and the per-trial running totals.

Every random number a step may use is taken eagerly, before the step, from the experiment's
random streams (:meth:`~safe_rl.training.agents.Agent.draws`; SARSA looks at the numbers of a
reset lane's choice ahead and uses them up only where a lane was reset), so the step itself is
a pure function of tensors, partial resets included. With ``compile=True`` it runs under
``torch.compile`` as one graph where it can: with a native interval (RK4 or Dormand-Prince) the
interval is the custom operator ``safe_rl::native_interval`` inside it; with a compiled torch
Dormand–Prince interval (a system written only in torch) the interval is traced into it, its
step attempts a ``torch.while_loop`` of the graph. Otherwise (a torch RK4 or an eager torch
interval, or a system whose code the step's graph cannot hold whole) the step runs as two
graphs, before and after the interval, which runs as its integrator is configured.
"""

from __future__ import annotations

import dataclasses
import functools
import hashlib
import logging
import types
from typing import NamedTuple

import torch

from safe_rl.compile_options import COMPILE_FAILURES, RECOMPILE_LIMIT, compile_failure, host_wrapper_options
from safe_rl.envs.tensor_step import ConstrainedStep
from safe_rl.integration.masks import any_lane
from safe_rl.training.agents import Agent
from safe_rl.training.lane_groups import lane_key
from safe_rl.transforms.lyapunov_constraint import uncovered_step

log = logging.getLogger(__name__)

#: inductor options of the compiled step: a buffer read more than once (the features ``φ``) is
#: computed once rather than inlined into each reader, and the fixed shapes are not re-asserted
#: on every call (each measurably cheaper: ``python benchmarks/step_breakdown.py``); with the
#: device's own (:func:`~safe_rl.compile_options.host_wrapper_options`)
COMPILE_OPTIONS = {"realize_reads_threshold": 1, "size_asserts": False}

#: the running totals of each lane's current trial, as the columns of ``LaneState.acc``
ACCUMULATORS = ("ret", "violations", "corrections", "w_sum", "steps")

#: the columns of ``StepOutcome.record``: whether the lane's trial ended (recorded) in the step,
#: its index, and the fields of :class:`~safe_rl.training.records.TrialRecords` it fills
#: (``end_time`` NaN where truncated; counts exact in float64)
RECORD_COLUMNS = ("ended", "trial", "end_time", "ret", "mean_w", "steps", "violations", "corrections", "truncated")


class LaneState(NamedTuple):
    """What the lanes carry from one step to the next (all tensors, lanes first)."""

    x: torch.Tensor  # (N, n) state
    t: torch.Tensor  # (N, 1) time since the lane's reset
    action: torch.Tensor  # (N, 1) parameter (CACLA) or (N,) index (SARSA) to take at x
    phi: torch.Tensor  # (N, U) the agent's features of x
    trial: torch.Tensor  # (N,) int64 trials finished
    acc: torch.Tensor  # (N, 5) float64 running totals of the current trial (ACCUMULATORS)


class StepOutcome(NamedTuple):
    """What the loop needs from a step to keep its records."""

    totals: torch.Tensor  # (N, 5) the running totals including this step (before the reset)
    done: torch.Tensor  # (N,) the trial ended (goal or step limit); the lane was reset
    applied: torch.Tensor  # (N,) the applied parameter
    violation: torch.Tensor  # (N,) the audit flagged the step
    not_finite: torch.Tensor  # (N,) the state, L or the applied parameter is not finite
    record: torch.Tensor  # (N, len(RECORD_COLUMNS)) float64: each lane's trial record, if one ended
    any: torch.Tensor  # (3 + B,) bool: any lane done, any ended, any violation, then per block of
    #                    lanes whether one of its lanes was done (read with one sync)


#: the guards a compiled step keeps: those on tensors, parameters (the weights) included
_TENSOR_GUARDS = functools.partial(torch.compiler.keep_tensor_guards_unsafe, keep_parameters=True)

#: compiled steps by what they bake in (see :func:`_compiled_step`)
_COMPILED: dict[str, object] = {}

#: the keys of steps whose one graph with the torch interval traced into it could not be
#: compiled: a later step of the same key (a rebuilt env, a resumed run) goes to two graphs at once
_UNTRACEABLE: set[str] = set()


def _compiled_step(key: str, fullgraph: bool, device, loop: bool = False):
    """``torch.compile`` of :meth:`TrainingStep._step`, one per ``key``, with tensor guards only.

    Dynamo keys its cache on the code object; each ``key`` gets a private copy of the code, so
    a graph is reused only by steps with the same key: everything the step reads that is not a
    tensor is in it (every config value but the seed and the name; the env's system, its
    parameters, interval, step limit, integrator and audit tolerance; the lanes of each block,
    which the random numbers are laid out by, and so the lane count, their sum). Tensors — states,
    weights, the per-lane value table — are inputs of the graph, and only their shapes, dtypes
    and strides are guarded (checking every config constant on every call costs more than a
    20-lane step's arithmetic).

    Every key compiles one graph with static shapes, the default of a first compile; with the
    lane count in the key no shape changes under a key, so the step does not need
    ``dynamic=False``, which re-applies a config patch on every call (measurably dearer per step).
    ``loop``: the graph holds a ``torch.while_loop`` (a traced torch Dormand–Prince interval),
    which decides the host wrapper (:func:`~safe_rl.compile_options.host_wrapper_options`).
    """
    if key not in _COMPILED:
        fn = TrainingStep._step
        # the copy's own name: dynamo keeps what it learns of a function between compiles (a float
        # or a size that changed becomes symbolic: "automatic dynamic", also saved in the compile
        # cache) by the code's file, line and name, so that a copy named as the others would
        # inherit their changes (e.g. another system's interval length, another lane count)
        name = f"_step_{hashlib.sha256(key.encode()).hexdigest()[:16]}"
        code = fn.__code__.replace(co_name=name, co_qualname=f"TrainingStep.{name}")
        private = types.FunctionType(code, fn.__globals__, name, fn.__defaults__, fn.__closure__)
        options = {"guard_filter_fn": _TENSOR_GUARDS, **COMPILE_OPTIONS,
                   **host_wrapper_options(device, loop=loop)}
        _COMPILED[key] = torch.compile(private, fullgraph=fullgraph, recompile_limit=RECOMPILE_LIMIT, options=options)
    return _COMPILED[key]


class TrainingStep:
    """``state -> (state, outcome, flags)`` for the lanes of one env, eager or compiled.

    Args:
        env: the experiment's constrained env (:func:`safe_rl.training.loop.make_training_env`).
        agent: its learner.
        trials: trials per lane; a lane stops learning after that many (it keeps stepping
            until every lane of the env has finished).
        compile: run the step under ``torch.compile`` (one graph with a native or a compiled
            torch Dormand–Prince interval, two around any other torch interval).

    Examples:
        >>> import torch
        >>> from safe_rl.training import ExperimentConfig
        >>> from safe_rl.training.agents import build_agent
        >>> from safe_rl.training.loop import make_training_env
        >>> from safe_rl.training.step import TrainingStep
        >>> cfg = ExperimentConfig(algorithm="cacla", runs=2, trials=3)
        >>> env = make_training_env(cfg, "cpu")
        >>> agent = build_agent(cfg, env.base_env.system, torch.Generator().manual_seed(0), "cpu")
        >>> step = TrainingStep(env, agent, cfg.trials)
        >>> state, outcome, flags = step(step.start())
        >>> state.t.squeeze(-1).tolist(), outcome.violation.tolist()
        ([0.25, 0.25], [False, False])
    """

    def __init__(self, env, agent: Agent, trials: int, *, compile: bool = False) -> None:
        self.transition = ConstrainedStep(env)
        self.agent = agent
        self.trials = int(trials)
        self.device = env.device
        #: the env's integrator (the step tells it whether the step's graph traces its interval)
        self.integrator = integrator = self.transition.base.integrator
        #: ``compiled`` or ``eager``: decided here, once
        self.mode = "compiled" if compile else "eager"
        #: the torch Dormand–Prince interval is traced into the step's one graph (see _compile)
        self.traces_interval = False
        if self.mode == "compiled":
            self._fn = self._compile(traced=integrator.native is None and integrator.backend == "compiled-dopri5")
        else:
            self._fn = self._step

    def _compile(self, traced: bool):
        """The compiled step: one graph with a native interval (an operator node of it) or, with
        ``traced``, the torch Dormand–Prince interval traced into it; else two graphs around the
        torch interval, which runs as its integrator is configured (``Integrator._torch_interval``)."""
        integrator = self.integrator
        base, agent = self.transition.base, self.agent
        system = base.system

        def key(traced: bool) -> str:
            return repr((lane_key(agent.cfg), f"{type(system).__module__}.{type(system).__qualname__}",
                         repr(getattr(system, "params", None)), base.dt, base.max_steps, str(base.dtype),
                         self.transition.constraint.tolerance, self.transition.constraint.certified_level,
                         self.transition.constraint.certified_floor,
                         dataclasses.asdict(integrator.config),
                         integrator.backend, getattr(integrator.native, "handle", None), str(self.device),
                         self.trials, tuple(agent.block_sizes), traced))

        traced = traced and key(True) not in _UNTRACEABLE
        whole = integrator.native is not None or traced
        self.traces_interval = traced
        self._key = key(traced)
        log.info("training step: compiled, %s (%s interval%s)", "one graph" if whole else
                 "two graphs around the interval", integrator.backend, ", traced into it" if traced else "")
        return functools.partial(_compiled_step(self._key, fullgraph=whole, device=self.device, loop=traced), self)

    # ---- the first action ---------------------------------------------------------------------
    @torch.no_grad()
    def start(self) -> LaneState:
        """Every lane at its start state with its first action (draws from the agent's generator)."""
        base, agent = self.transition.base, self.agent
        n = base.batch_size[0]
        fresh = base.reset_tensors()
        x, t = fresh["observation"], fresh["time"]
        trial = torch.zeros(n, dtype=torch.int64, device=self.device)
        acc = torch.zeros(n, len(ACCUMULATORS), dtype=torch.float64, device=self.device)
        phi = agent.features(x)
        action = agent.act(x, phi, agent.level(trial), agent.action_draws(agent.draws(t)))
        agent.used_draws([False] * len(agent.block_sizes))
        return LaneState(x, t, action, phi, trial, acc)

    # ---- one step ---------------------------------------------------------------------------
    @torch.no_grad()
    def __call__(self, state: LaneState) -> tuple[LaneState, StepOutcome, tuple[bool, bool, bool]]:
        """One step: the next state, what happened, and ``(any done, any ended, any violation)``."""
        agent = self.agent
        # CACLA draws the next action's noise (it acts after its update); SARSA the numbers of its
        # choice at s' and of a reset lane's choice at its start state
        draws = agent.draws(state.t)
        # (the integrator is the env's: another step on the same env may have set it otherwise)
        self.integrator.traced_by_caller = self.traces_interval
        try:
            new, outcome = self._fn(state, draws)
        except COMPILE_FAILURES as err:
            if not self.traces_interval:
                raise
            # e.g. a graph break in the system's code, which the interval's while_loop cannot hold:
            # the step as two graphs around the interval from now on (nothing ran: a graph that
            # cannot be compiled fails before it runs, so the same draws serve the retry; a real
            # error in the code is raised again by the retry)
            log.warning("training step: the step's one graph, with the torch dopri5 interval traced into it, could "
                        "not be compiled (%s); the step runs as two graphs around the interval", compile_failure(err))
            _UNTRACEABLE.add(self._key)
            self._fn = self._compile(traced=False)
            self.integrator.traced_by_caller = False
            new, outcome = self._fn(state, draws)
        flags = outcome.any.tolist()  # (the step's one device sync)
        if len(flags) != 3 + len(agent.block_sizes):
            raise RuntimeError(f"the training step returned flags for {len(flags) - 3} blocks of lanes, the agent has "
                               f"{len(agent.block_sizes)}: a compiled step of another layout was reused")
        agent.used_draws(flags[3:])  # a reset lane's numbers only where its block had one
        return new, outcome, tuple(flags[:3])

    def _step(self, state: LaneState, draws: tuple[torch.Tensor, ...]) -> tuple[LaneState, StepOutcome]:
        agent = self.agent
        x, t, action, phi, trial, acc = state
        learning = trial < self.trials
        learn = learning.unsqueeze(-1).to(torch.float64)
        nxt = self.transition(x, t, action)
        obs_next, reward, terminated = nxt["observation"], nxt["reward"], nxt["terminated"]
        phi_next = agent.features(obs_next)
        if agent.chooses_next_action_first:  # SARSA: a' at s' from Q before the update, then the update
            next_values = agent.values(phi_next)
            next_action = agent.exploration.choose(next_values, agent.level(trial), *agent.action_draws(draws))
            agent.learn(phi, next_values, action, next_action, reward, terminated, learn)
        else:  # CACLA: the update, then the next action from the updated actor (below)
            agent.learn(x, phi, obs_next, phi_next, reward, terminated, action, nxt["applied_param"], learn)
        # the trial's running totals
        violation = uncovered_step(nxt)
        applied = nxt["applied_param"]
        step_values = torch.cat((reward, violation.to(acc.dtype), nxt["action_corrected"].to(acc.dtype), applied,
                                 torch.ones_like(reward)), -1)
        totals = acc + step_values
        done = nxt["done"].squeeze(-1)
        ended = done & learning
        trial_next = trial + ended.to(trial.dtype)
        acc_next = torch.where(done.unsqueeze(-1), torch.zeros_like(totals), totals)
        # partial reset, and the action at the next state
        x_next, t_next = obs_next, nxt["time"]
        phi_root = phi_next
        if any_lane(done):
            x_next, t_next = self.transition.reset(done, obs_next, nxt["time"])
            phi_root = torch.where(done.unsqueeze(-1), agent.features(x_next), phi_next)
            if agent.chooses_next_action_first:  # SARSA: a reset lane chooses anew at its start state
                fresh = agent.act(x_next, phi_root, agent.level(trial_next), agent.action_draws(draws, reset=True))
                next_action = torch.where(done, fresh, next_action)
        if not agent.chooses_next_action_first:
            next_action = agent.act(x_next, phi_root, agent.level(trial_next), agent.action_draws(draws))
        not_finite = ~(torch.isfinite(obs_next).all(-1) & torch.isfinite(nxt["lyapunov"]).squeeze(-1)
                       & torch.isfinite(applied).squeeze(-1))
        flags = torch.cat((torch.stack((done.any(), ended.any(), violation.any())), agent.block_flags(done)))
        term = terminated.squeeze(-1)
        steps = totals[:, ACCUMULATORS.index("steps")]
        record = torch.stack((ended.to(totals.dtype), trial.to(totals.dtype),
                              torch.where(term, nxt["time"].squeeze(-1), torch.full_like(steps, float("nan"))),
                              totals[:, ACCUMULATORS.index("ret")], totals[:, ACCUMULATORS.index("w_sum")] / steps,
                              steps, totals[:, ACCUMULATORS.index("violations")],
                              totals[:, ACCUMULATORS.index("corrections")], (~term).to(totals.dtype)), -1)
        outcome = StepOutcome(totals, done, applied.squeeze(-1), violation.squeeze(-1), not_finite, record, flags)
        return LaneState(x_next, t_next, next_action, phi_root, trial_next, acc_next), outcome
