"""Cost of one decision interval in C: RK4 × 40 against the adaptive Dormand-Prince.

Every kernel integrates the same 20 lanes of the pendulum along training-like trajectories
(constant ``w`` from 0.05 to 2 ·u_max from the start state, a lane back at the start when it
reaches the goal), in the same process; the script prints microseconds per lane-interval,
stage evaluations per lane-interval (dopri5: step attempts per lane × 6) and each
kernel's ratio to RK4 × 40, then what calling a kernel through the torch operator
``safe_rl::native_interval`` (as a compiled training step does) adds to calling it directly. End-time accuracy of each method: ``docs/speed.md``.

    python benchmarks/bench_native.py [--lanes 20] [--intervals 400]
"""

from __future__ import annotations

import argparse
import time

import torch

from safe_rl.integration.clf import DEFAULT_SLACK
from safe_rl.integration.native import NativeDopri5, NativeRK4
from safe_rl.systems import Pendulum


def _run(kernel, p: Pendulum, w: torch.Tensor, intervals: int) -> tuple[float, float]:
    """``(µs per lane-interval, step attempts per lane-interval)`` along the trajectories."""
    n = w.shape[0]
    q = p.prepare_param(w)
    x = p.start_state(n)
    attempts, seconds = 0, 0.0
    for _ in range(intervals):
        start = time.perf_counter()
        r = kernel(x, q)
        seconds += time.perf_counter() - start
        attempts += getattr(kernel, "mean_attempts", r.attempts)
        x = torch.where(r.hit.unsqueeze(-1), p.start_state(n), p.wrap(r.x))
    return 1e6 * seconds / (intervals * n), attempts / intervals


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--lanes", type=int, default=20)
    parser.add_argument("--intervals", type=int, default=400)
    args = parser.parse_args()
    torch.set_num_threads(1)
    p = Pendulum()
    native = p.native_system()
    w = torch.linspace(0.05, 2.0, args.lanes, dtype=torch.float64).unsqueeze(-1) * p.params.u_max
    slack = DEFAULT_SLACK  # the CLF-aware acceptance, as every env of the pendulum runs it
    kernels = {"rk4 x 40": NativeRK4(native, 0.25, 40, slack=slack),
               "dopri5 rtol 1e-6, atol 1e-9": NativeDopri5(native, 0.25, rtol=1e-6, atol=1e-9, slack=slack),
               "dopri5 rtol 1e-3, atol 1e-6 (MATLAB)": NativeDopri5(native, 0.25, rtol=1e-3, atol=1e-6, slack=slack)}
    for kernel in kernels.values():  # warm-up (the build is cached)
        _run(kernel, p, w, 5)
    base = None
    for name, kernel in kernels.items():
        us, attempts = _run(kernel, p, w, args.intervals)
        evals = 4 * 40 if isinstance(kernel, NativeRK4) else 6 * attempts
        base = base or us
        print(f"{name:38s} {us:7.2f} µs per lane-interval  {evals:6.1f} stage evaluations per lane-interval  "
              f"{us / base:.2f}x rk4 x 40")
    print(f"({args.lanes} lanes, {args.intervals} intervals each, one thread)")
    # what a compiled training step pays to reach the kernel (the operator safe_rl::native_interval),
    # on an empty batch so that the C loop's own time (and its noise) is out of the difference
    rk4 = kernels["rk4 x 40"]
    x, q = p.start_state(0), p.prepare_param(w[:0])
    direct = _best_call(lambda: rk4.run(x, q))
    through = _best_call(lambda: torch.ops.safe_rl.native_interval(x, q, rk4.handle))
    print(f"calling the kernel on an empty batch: directly {direct:.2f} µs, through the operator "
          f"safe_rl::native_interval {through:.2f} µs (dispatch {through - direct:.2f} µs)")


def _best_call(fn, calls: int = 2000, repeats: int = 5) -> float:
    """The fastest of ``repeats`` means over ``calls`` calls, in µs."""
    best = float("inf")
    for _ in range(repeats):
        start = time.perf_counter()
        for _ in range(calls):
            fn()
        best = min(best, (time.perf_counter() - start) / calls)
    return 1e6 * best


if __name__ == "__main__":
    main()
