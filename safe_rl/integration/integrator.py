"""One object that integrates a closed loop over a decision interval, eager or compiled."""

from __future__ import annotations

import functools
import logging
from dataclasses import dataclass
from typing import Callable, Literal

import torch

from safe_rl.compile_options import COMPILE_FAILURES, RECOMPILE_LIMIT, compile_failure, host_wrapper_options
from safe_rl.integration.clf import DEFAULT_SLACK
from safe_rl.integration.dopri5 import dopri5_functions, dopri5_interval, integrate_dopri5
from safe_rl.integration.events import IntervalResult
from safe_rl.integration.native import NativeDopri5, NativeRK4, NativeSystem, NativeUnavailable
from safe_rl.integration.rk4 import (as_columns, check_substeps, event_as_columns, integrate_rk4, rk4_chunk,
                                    rk4_refine)

log = logging.getLogger(__name__)

Method = Literal["dopri5", "rk4"]

#: inductor splits a graph into kernels of at most 64 nodes by default, which cuts an RK4 chunk
#: into several kernels with a buffer allocated per call for each value between them; a larger
#: limit fuses a chunk into a couple of kernels with few buffers, faster per call and the same
#: numbers bitwise (pointwise fusion does not reorder arithmetic); the fixed shapes are not
#: re-asserted on every call. (The compiles are ``dynamic=False``: every Integrator of the process
#: shares their cache, and a new lane count must compile static graphs again, not dynamic ones.)
COMPILE_OPTIONS = {"max_fusion_size": 4096, "size_asserts": False}


#: the tolerances dopri5 accepts: up to MATLAB ode45's default rtol (1e-3), down to a few ulps
TOLERANCE_RANGE = {"rtol": (1e-12, 1e-3), "atol": (1e-15, 1e-3)}


@dataclass
class IntegratorConfig:
    """How intervals are integrated.

    ``dopri5`` with ``rtol=1e-6, atol=1e-9`` agrees with a tight scipy RK45 solve within about
    a millisecond of end-time (see tests). ``rk4`` is the fixed-cost alternative; its step must
    stay inside RK4's stability limit for the pendulum's dissipation law, whose rate near the
    separatrix is ``k·θ̇² ≤ 100·4``: ``h ≤ 2.78/400`` s, hence 40 substeps of 0.25 s.
    """

    method: Method = "dopri5"
    rtol: float = 1e-6
    atol: float = 1e-9
    substeps: int = 40  # rk4 only
    chunk: int = 5  # rk4 only: unrolled steps per (compiled) call
    #: ``torch.compile`` the RK4 chunk, or the whole dopri5 interval (the first call compiles: docs/speed.md)
    compile: bool = False
    #: run each interval as one C loop (RK4, or the adaptive Dormand-Prince) when the system supplies
    #: its closed loop in C (``system.native_system()``, CPU, float64); otherwise the torch path above
    native: bool = False
    #: how far ``L`` may rise over an interval of a closed loop that descends by construction
    #: before a step is refused (:mod:`safe_rl.integration.clf`): must stay below the audit's
    #: tolerance. ``None``: half the audit's tolerance under ``make_env``
    #: (:data:`~safe_rl.integration.clf.DEFAULT_SLACK` for an env built directly)
    lyapunov_slack: float | None = None

    def validate(self) -> None:
        """Raise ``ValueError`` naming the first bad field."""
        if self.method not in ("dopri5", "rk4"):
            raise ValueError(f"method must be 'dopri5' or 'rk4', got {self.method!r}")
        for name, (low, high) in TOLERANCE_RANGE.items():
            value = getattr(self, name)
            if not low <= value <= high:  # (False for NaN too)
                raise ValueError(f"{name} must lie in [{low:g}, {high:g}] (looser tolerances let integration error "
                                 f"pass the audit's; tighter ones never finish), got {value!r}")
        check_substeps(self.substeps, self.chunk)
        slack = self.lyapunov_slack
        if slack is not None and (isinstance(slack, bool) or not isinstance(slack, (int, float))
                                  or not 0 <= slack < 1):
            raise ValueError(f"lyapunov_slack must be a number in [0, 1) (below the audit's tolerance), got {slack!r}")


def _describe(c: IntegratorConfig) -> str:
    if c.method == "rk4":
        return f"rk4 ({c.substeps} substeps{', compile' if c.compile else ''}{', native' if c.native else ''})"
    return f"dopri5 (rtol {c.rtol:g}, atol {c.atol:g}{', compile' if c.compile else ''}{', native' if c.native else ''})"


class Integrator:
    """Integrates ``ẋ = rhs(x, w)`` over ``duration`` for every lane, locating goal entries.

    The backend is chosen here, from the config and what can run (:attr:`backend`, stated
    in one log line; a native kernel that cannot run falls back to the torch method with a
    warning saying why): ``native-rk4`` or ``native-dopri5`` (the system's C closed loop, one C
    loop per interval, CPU float64), else the torch ``rk4`` or ``dopri5``, compiled or eager as
    configured (a dopri5 interval that cannot be compiled runs eagerly from its first call, with
    a warning, and :attr:`backend` says so from then on).

    Examples:
        >>> import torch
        >>> from safe_rl.systems import Pendulum
        >>> from safe_rl.integration import Integrator
        >>> p = Pendulum()
        >>> integ = Integrator(p.closed_loop, p.goal_event, 0.25)
        >>> x = p.start_state(3)
        >>> integ(x, torch.full((3, 1), 0.225, dtype=torch.float64)).x.shape
        torch.Size([3, 2])
    """

    def __init__(self, rhs: Callable, event: Callable | None, duration: float,
                 config: IntegratorConfig | None = None, prepare: Callable | None = None, *,
                 rhs_columns: Callable | None = None, event_columns: Callable | None = None,
                 native: NativeSystem | None = None, device: torch.device | str = "cpu",
                 dtype: torch.dtype = torch.float64, lyapunov: Callable | None = None) -> None:
        self.config = config or IntegratorConfig()
        self.config.validate()
        if not duration > 0:
            raise ValueError(f"duration must be > 0, got {duration!r}")
        self.rhs, self.event, self.duration = rhs, event, float(duration)
        self.prepare = prepare  # per-interval precomputation of the held parameter
        c = self.config
        #: ``L`` of a closed loop that descends by construction, and how far it may rise in an
        #: interval (:mod:`safe_rl.integration.clf`); ``None``: no CLF-aware acceptance
        self.lyapunov = lyapunov
        self.slack = None if lyapunov is None else float(DEFAULT_SLACK if c.lyapunov_slack is None
                                                          else c.lyapunov_slack)
        self._refine = None
        if c.method == "rk4":  # rk4 runs on state columns (see safe_rl.integration.rk4)
            self.rhs = rhs_columns or as_columns(rhs)
            self.event = event_columns or (event_as_columns(event) if event is not None else None)
            h = self.duration / c.substeps
            step = functools.partial(rk4_chunk, self.rhs, self.event, h, c.chunk)
            if c.compile and self.event is not None:
                refine = functools.partial(rk4_refine, self.event, h, self.duration)
                self._refine = torch.compile(refine, dynamic=False)
            self._step = torch.compile(step, dynamic=False, options=COMPILE_OPTIONS) if c.compile else step
        else:  # the whole interval, its attempts a loop inside the graph when compiled
            start, advance = dopri5_functions(rhs, self.duration, event=event, rtol=c.rtol, atol=c.atol,
                                              lyapunov=lyapunov, slack=self.slack or 0.0)
            self._eager_interval = functools.partial(dopri5_interval, start, advance)
            options = {**COMPILE_OPTIONS, **host_wrapper_options(device, loop=True)}
            self._step = (torch.compile(self._eager_interval, dynamic=False, fullgraph=True,
                                        recompile_limit=RECOMPILE_LIMIT, options=options)
                          if c.compile else self._eager_interval)
        #: set by a compiled caller that traces the torch Dormand–Prince interval into its own graph
        #: (the training step: :class:`~safe_rl.training.step.TrainingStep`); see :meth:`__call__`
        self.traced_by_caller = False
        self.native, fallback = self._native_kernel(native, device, dtype)
        #: what runs: ``native-rk4``, ``native-dopri5``, ``compiled-rk4``, ``eager-rk4``,
        #: ``compiled-dopri5`` or ``eager-dopri5`` (decided here, but for the fallback above)
        kind = "native" if self.native is not None else "compiled" if c.compile else "eager"
        self.backend = f"{kind}-{c.method}"
        if fallback:
            log.warning("integrator: %s asks for the native kernel, but %s; running %s", _describe(c), fallback,
                        self.backend)
        else:
            log.info("integrator: %s runs as %s", _describe(c), self.backend)

    def _native_kernel(self, native: NativeSystem | None, device, dtype
                       ) -> tuple[NativeRK4 | NativeDopri5 | None, str | None]:
        """The C kernel if the config asks for it and it can run here, else why not (``None``: not asked)."""
        c = self.config
        if not c.native:
            return None, None
        if native is None:
            return None, "the system has no native closed loop"
        if torch.device(device).type != "cpu" or dtype != torch.float64:
            return None, f"the native kernel runs on the CPU in float64, not {torch.device(device).type}/{dtype}"
        try:
            if c.method == "rk4":
                return NativeRK4(native, self.duration, c.substeps, slack=self.slack), None
            return NativeDopri5(native, self.duration, rtol=c.rtol, atol=c.atol, slack=self.slack), None
        except NativeUnavailable as err:
            return None, f"it is unavailable ({err})"

    def __call__(self, x: torch.Tensor, w: torch.Tensor) -> IntervalResult:
        """Integrate one interval from ``x`` (``(N, n)``) with ``w`` (``(N, p)``) held.

        With ``prepare``, ``rhs`` receives ``prepare(w)`` instead of ``w``. For ``rk4`` a
        ``rhs_columns``/``event_columns`` pair (the same functions on tuples of ``(N, 1)``
        state columns) lets a compiled chunk fuse into one loop; without it the tensor forms
        are adapted.
        """
        if self.prepare is not None:
            w = self.prepare(w)
        if self.native is not None:  # (inside torch.compile: one custom-operator node)
            return self.native(x, w)
        if self.traced_by_caller and self.backend == "compiled-dopri5" and torch.compiler.is_compiling():
            # the caller's graph holds the interval, its attempts a while_loop in it, rather than
            # calling out of the graph into the interval's own; the attempts are not counted there
            # (as for the native operator inside a graph)
            x_end, hit, hit_time, _ = self._eager_interval(x, w)
            return IntervalResult(x=x_end, hit=hit, hit_time=hit_time, attempts=0)
        return self._torch_interval(x, w)

    @torch.compiler.disable
    def _torch_interval(self, x: torch.Tensor, w: torch.Tensor) -> IntervalResult:
        """The torch RK4 or dopri5 interval, called out of a compiled caller's graph (unless the
        caller traces the compiled dopri5 interval itself: ``traced_by_caller``): it runs as
        configured (its own compiled chunks, the compiled dopri5 interval's one graph, or eagerly)."""
        c = self.config
        if c.method == "rk4":
            return integrate_rk4(self.rhs, x, w, self.duration, event=self.event, substeps=c.substeps,
                                 chunk=c.chunk, chunk_fn=self._step, refine_fn=self._refine, columns=True,
                                 lyapunov=self.lyapunov, slack=self.slack or 0.0)
        try:
            return integrate_dopri5(self.rhs, x, w, self.duration, event=self.event, rtol=c.rtol, atol=c.atol,
                                    interval_fn=self._step, lyapunov=self.lyapunov, slack=self.slack or 0.0)
        except COMPILE_FAILURES as err:
            if self._step is self._eager_interval:
                raise
            # e.g. a vector field torch.compile cannot capture whole (a graph break in the system's
            # code cannot sit inside the attempts' loop): the same definition, eagerly, from now on
            # (a real error in the system's code is raised again by the eager run)
            log.warning("integrator: the torch dopri5 interval could not be compiled (%s); running it eagerly",
                        compile_failure(err))
            self._step, self.backend = self._eager_interval, "eager-dopri5"
            return self._torch_interval(x, w)
