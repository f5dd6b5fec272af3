"""Decision intervals in plain C for systems that supply their closed loop in C (CPU only).

A compiled ``torch`` interval spends most of its time on per-call machinery (guards,
wrappers, buffer allocation), not on arithmetic; at the 20 lanes of one experiment that is
most of an interval's cost. A system that provides its vector field and goal event as two
small C functions (:class:`NativeSystem`) gets the whole interval — every RK4 substep
(:class:`NativeRK4`) or every adaptive Dormand–Prince step (:class:`NativeDopri5`), the entry
test and the entry refinement — as one C loop over lanes, built once with the system's C
compiler (well under a second) into a cache folder and called through ``ctypes`` (inside
``torch.compile``, as the custom operator ``safe_rl::native_interval``). The arithmetic is
that of :mod:`safe_rl.integration.rk4`, :mod:`safe_rl.integration.dopri5` and
:mod:`safe_rl.integration.events` (tested to agree to rounding).

The libraries are built and cached by :mod:`safe_rl.integration.native_cache` (what a cached
library must be to load, and the trust model, are stated there).
"""

from __future__ import annotations

import ctypes
from dataclasses import dataclass
from pathlib import Path

import torch

from safe_rl.integration import dopri5, rk4
from safe_rl.integration.dopri5 import MAX_ATTEMPTS
from safe_rl.integration.events import IntervalResult
from safe_rl.integration.native_cache import NativeUnavailable, build  # noqa: F401  (NativeUnavailable: public here)

KERNEL_SOURCE = Path(__file__).with_name("native") / "rk4_interval.c"
DOPRI5_SOURCE = Path(__file__).with_name("native") / "dopri5_interval.c"


@dataclass(frozen=True)
class NativeSystem:
    """A system's closed loop in C, for :class:`NativeRK4` and :class:`NativeDopri5`.

    ``source`` defines ``STATE_DIM``, ``PREP_DIM``, ``rhs(c, x, q, dx)``, ``event(c, x)`` and
    ``lyapunov(c, x)`` (the system's ``L``, for the CLF-aware acceptance; see
    ``native/rk4_interval.c``); ``constants`` are passed as ``c``. ``q`` is the lane's
    ``system.prepare_param(w)`` (``PREP_DIM`` columns).
    """

    source: str
    constants: tuple[float, ...]
    state_dim: int
    prep_dim: int


def _declare(dll: ctypes.CDLL) -> ctypes.CDLL:
    """The interval kernels' C signatures, set on a library :func:`build` loaded."""
    fn = dll.safe_rl_rk4_interval
    fn.restype = None
    fn.argtypes = [ctypes.c_int64, ctypes.c_void_p, ctypes.c_void_p, ctypes.c_void_p, ctypes.c_double,
                   ctypes.c_int64, ctypes.c_int64, ctypes.c_double, ctypes.c_void_p, ctypes.c_void_p,
                   ctypes.c_void_p]
    fn = dll.safe_rl_dopri5_interval
    fn.restype = ctypes.c_int64
    fn.argtypes = [ctypes.c_int64, ctypes.c_void_p, ctypes.c_void_p, ctypes.c_void_p, ctypes.c_double,
                   ctypes.c_double, ctypes.c_double, ctypes.c_int64, ctypes.c_int64, ctypes.c_double,
                   ctypes.c_void_p, ctypes.c_void_p, ctypes.c_void_p, ctypes.c_void_p]
    return dll


def controller_defines() -> str:
    """The step controllers' constants of :mod:`~safe_rl.integration.dopri5` and
    :mod:`~safe_rl.integration.rk4` as C ``#define`` lines (``repr`` of a float reads back as the
    same double in C), so the kernels have no copy of them."""
    values = {"RK4_REFINEMENTS": float(rk4.REFINEMENTS), "DP_SAFETY": dopri5.SAFETY, "DP_MIN_FACTOR": dopri5.MIN_FACTOR, "DP_MAX_FACTOR": dopri5.MAX_FACTOR,
              "DP_MIN_STEP": dopri5.MIN_STEP, "DP_PACE_START": float(dopri5.PACE_START),
              "DP_CLF_SHRINK": dopri5.CLF_SHRINK}
    return "\n".join(f"#define {name} {float(value)!r}" for name, value in values.items())


def kernel_source(system: NativeSystem) -> str:
    """What :func:`kernels` compiles: the system's C closed loop and both interval kernels."""
    return "\n".join((system.source, controller_defines(), KERNEL_SOURCE.read_text(), DOPRI5_SOURCE.read_text()))


def kernels(system: NativeSystem) -> ctypes.CDLL:
    """The system's C closed loop built with both interval kernels (RK4 and Dormand-Prince)."""
    return _declare(build(kernel_source(system)))


class NativeRK4:
    """One decision interval of ``system`` in C: ``(x, prepared) -> IntervalResult``.

    Args:
        system: the closed loop in C.
        duration: the interval, seconds.
        substeps: RK4 steps per interval.
        slack: with a value, the CLF-aware refinement of
            :func:`~safe_rl.integration.rk4.integrate_rk4` (its ``lyapunov``/``slack``) on the
            system's C ``lyapunov``; ``None``: off.

    Raises:
        NativeUnavailable: if the kernel cannot be built here.

    Examples:
        >>> import torch
        >>> from safe_rl.systems import Pendulum
        >>> from safe_rl.integration.native import NativeRK4
        >>> p = Pendulum()
        >>> step = NativeRK4(p.native_system(), 0.25, 40)
        >>> w = torch.full((3, 1), 0.225, dtype=torch.float64)
        >>> step(p.start_state(3), p.prepare_param(w)).x.shape
        torch.Size([3, 2])
    """

    def __init__(self, system: NativeSystem, duration: float, substeps: int, *, slack: float | None = None) -> None:
        rk4.check_substeps(substeps)
        self.system = system
        self.duration = float(duration)
        self.substeps = int(substeps)
        self.slack = None if slack is None else float(slack)
        self._fn = kernels(system).safe_rl_rk4_interval
        self._constants = torch.tensor(system.constants, dtype=torch.float64)
        self.handle = _register(self, (self.duration, self.substeps, self.slack))

    def __call__(self, x: torch.Tensor, prepared: torch.Tensor) -> IntervalResult:
        """Integrate every lane of ``x`` (``(N, n)``, float64, CPU) with ``prepared`` held.

        Inside ``torch.compile`` the call is the custom operator ``safe_rl::native_interval``, so
        a compiled training step keeps the interval in its graph (one opaque node).
        """
        return _call(self, x, prepared)

    def run(self, x: torch.Tensor, prepared: torch.Tensor):
        """The C loop itself: ``(x_out, hit, hit_time)`` for float64 CPU inputs."""
        x, q, (x_out, hit, hit_time) = x.contiguous(), prepared.contiguous(), _outputs(x)
        use_clf, slack = (0, 0.0) if self.slack is None else (1, self.slack)
        self._fn(x.shape[0], x.data_ptr(), q.data_ptr(), self._constants.data_ptr(), self.duration, self.substeps,
                 use_clf, slack, x_out.data_ptr(), hit.data_ptr(), hit_time.data_ptr())
        return x_out, hit, hit_time


class NativeDopri5:
    """One decision interval of ``system`` by adaptive Dormand-Prince in C, lane by lane.

    The accelerator of :func:`safe_rl.integration.dopri5.integrate_dopri5` (first step
    ``duration / 4``, the same controller and goal-entry location; equal to it to rounding,
    tested): for the pendulum about a fifth of the stage evaluations of RK4 × 40 at a better
    end-time accuracy (``docs/speed.md``).

    Args:
        system: the closed loop in C.
        duration: the interval, seconds.
        rtol, atol: the error tolerances.
        max_attempts: step attempts per lane; a lane that spends them, or cannot proceed at all,
            ends NaN (the rules of :func:`~safe_rl.integration.dopri5.integrate_dopri5`).
        slack: with a value, the CLF-aware acceptance of ``integrate_dopri5`` (its
            ``lyapunov``/``slack``) on the system's C ``lyapunov``; ``None``: off.

    Raises:
        NativeUnavailable: if the kernel cannot be built here.

    Examples:
        >>> import torch
        >>> from safe_rl.systems import Pendulum
        >>> from safe_rl.integration.native import NativeDopri5
        >>> p = Pendulum()
        >>> step = NativeDopri5(p.native_system(), 0.25, rtol=1e-6, atol=1e-9)
        >>> w = torch.full((3, 1), 0.225, dtype=torch.float64)
        >>> step(p.start_state(3), p.prepare_param(w)).x.shape
        torch.Size([3, 2])
    """

    def __init__(self, system: NativeSystem, duration: float, *, rtol: float, atol: float,
                 max_attempts: int = MAX_ATTEMPTS, slack: float | None = None) -> None:
        self.system = system
        self.duration, self.rtol, self.atol = float(duration), float(rtol), float(atol)
        self.max_attempts = int(max_attempts)
        self.slack = None if slack is None else float(slack)
        self._fn = kernels(system).safe_rl_dopri5_interval
        self._constants = torch.tensor(system.constants, dtype=torch.float64)
        self._attempts = (ctypes.c_int64 * 2)()  # the slowest lane's attempts, and the sum over lanes
        self._lanes = 1
        self.handle = _register(self, (self.duration, self.rtol, self.atol, self.max_attempts, self.slack))

    def __call__(self, x: torch.Tensor, prepared: torch.Tensor) -> IntervalResult:
        """Integrate every lane of ``x`` (``(N, n)``, float64, CPU) with ``prepared`` held."""
        return _call(self, x, prepared)

    def run(self, x: torch.Tensor, prepared: torch.Tensor):
        """The C loop itself: ``(x_out, hit, hit_time)``; a lane that cannot proceed ends NaN."""
        x, q, (x_out, hit, hit_time) = x.contiguous(), prepared.contiguous(), _outputs(x)
        n = x.shape[0]
        use_clf, slack = (0, 0.0) if self.slack is None else (1, self.slack)
        status = self._fn(n, x.data_ptr(), q.data_ptr(), self._constants.data_ptr(), self.duration, self.rtol,
                          self.atol, self.max_attempts, use_clf, slack, x_out.data_ptr(), hit.data_ptr(),
                          hit_time.data_ptr(), self._attempts)
        self._lanes = max(n, 1)
        if status != 0:
            raise RuntimeError(f"the native dopri5 kernel returned status {status}")
        return x_out, hit, hit_time

    @property
    def attempts(self) -> int:
        """The most step attempts any lane needed in the last interval (as the batched loop counts)."""
        return int(self._attempts[0])

    @property
    def mean_attempts(self) -> float:
        """Step attempts per lane in the last interval, averaged over the lanes."""
        return int(self._attempts[1]) / self._lanes


def _outputs(x: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor, torch.Tensor]:
    """Fresh contiguous ``(x_out, hit, hit_time)`` buffers for a kernel run on ``x`` ``(N, n)``."""
    n = x.shape[0]
    return x.new_empty(x.shape), torch.empty(n, dtype=torch.bool), torch.empty(n, dtype=torch.float64)


def _call(kernel, x: torch.Tensor, prepared: torch.Tensor) -> IntervalResult:
    s = kernel.system
    if x.device.type != "cpu" or prepared.device.type != "cpu":
        raise ValueError("the native interval kernels run on the CPU only")
    if x.ndim != 2 or x.shape[1] != s.state_dim or prepared.shape != (x.shape[0], s.prep_dim):
        raise ValueError(f"expected x (N, {s.state_dim}) and prepared (N, {s.prep_dim}), got "
                         f"{tuple(x.shape)} and {tuple(prepared.shape)}")
    x, q = x.to(torch.float64), prepared.to(torch.float64)
    if torch.compiler.is_compiling():
        x_out, hit, hit_time = native_interval(x, q, kernel.handle)
        return IntervalResult(x=x_out, hit=hit, hit_time=hit_time, attempts=0)
    x_out, hit, hit_time = kernel.run(x, q)
    attempts = kernel.attempts if isinstance(kernel, NativeDopri5) else kernel.substeps
    return IntervalResult(x=x_out, hit=hit, hit_time=hit_time, attempts=attempts)


#: one kernel per distinct (kind, system, settings), by handle, so that the custom operator (which
#: takes plain values) can find it; equal kernels share a handle, so a compiled graph that names
#: it serves every env of that system
_KERNELS: dict[int, NativeRK4 | NativeDopri5] = {}
_HANDLES: dict[tuple, int] = {}


def _register(kernel, settings: tuple) -> int:
    key = (type(kernel).__name__, kernel.system, settings)
    if key not in _HANDLES:
        _HANDLES[key] = len(_HANDLES)
        _KERNELS[_HANDLES[key]] = kernel
    return _HANDLES[key]


def _native_interval_cpu(x: torch.Tensor, prepared: torch.Tensor, handle: int
                         ) -> tuple[torch.Tensor, torch.Tensor, torch.Tensor]:
    """The ``run`` of the native kernel ``handle`` as a torch operator (for ``torch.compile``)."""
    if x.requires_grad or prepared.requires_grad:
        raise RuntimeError("safe_rl::native_interval has no gradient; call it on tensors that do not require grad")
    return _KERNELS[handle].run(x, prepared)


def _native_interval_shapes(x, prepared, handle):
    n = x.shape[0]
    return x.new_empty(x.shape), x.new_empty(n, dtype=torch.bool), x.new_empty(n)  # (run returns contiguous)


# Registered on the dispatcher directly (schema, CPU kernel, shape function) rather than through
# ``torch.library.custom_op``, whose Python wrappers (autograd, redispatch) cost several times the
# dispatch itself per call (measured by ``benchmarks/bench_native.py``, docs/speed.md); the operator
# is functional (no aliasing in its schema) and refuses inputs that require grad (training runs
# under ``no_grad``). A fragment of the ``safe_rl`` namespace, defined once per process.
try:
    native_interval = torch.ops.safe_rl.native_interval
except AttributeError:
    _LIBRARY = torch.library.Library("safe_rl", "FRAGMENT")
    _LIBRARY.define("native_interval(Tensor x, Tensor prepared, int handle) -> (Tensor, Tensor, Tensor)")
    _LIBRARY.impl("native_interval", _native_interval_cpu, "CPU")
    torch.library.register_fake("safe_rl::native_interval", _native_interval_shapes, lib=_LIBRARY)
    native_interval = torch.ops.safe_rl.native_interval
