"""Lane-steps per second of the whole training loop against a straightforward reference.

Ours: ``safe_rl.training.train`` (batched env + LyapunovConstraint transform + RBF networks +
CACLA loss module's update) on ``--runs`` lanes. Reference, written for this comparison: one run
at a time in a Python loop, ``scipy.integrate.solve_ivp`` (RK45) per 0.25 s interval on the same
feedback law, and a numpy RBF CACLA update. With the ``bench`` extra installed, also the
hand-written numba loop of ``benchmarks/numba_cacla.py`` (one run, RK4 × 40, the same features
and updates, compiled). All are measured in the same process; the ratios are printed.

    python benchmarks/bench_training.py [--runs 20] [--trials 30] [--ref-steps 300] [--compare-compiled]
"""

from __future__ import annotations

import argparse
import dataclasses
import math
import sys
import time
from pathlib import Path

import numpy as np
import torch

from safe_rl.integration.integrator import IntegratorConfig
from safe_rl.training import ExperimentConfig, train

sys.path.insert(0, str(Path(__file__).resolve().parent.parent / "tests"))
sys.path.insert(0, str(Path(__file__).resolve().parent))
import reference  # noqa: E402  (the scipy oracle the tests hold the package to)


class NumpyRBF:
    """34 × 31 Gaussian units (θ periodic), widths as in safe_rl (σ_j = spacing_j²)."""

    def __init__(self):
        self.c0 = -math.pi + 2 * math.pi / 34 * np.arange(34)
        self.c1 = np.linspace(-3, 3, 31)
        self.s0, self.s1 = (2 * math.pi / 34) ** 2, 0.2**2

    def features(self, x):
        d0 = (x[0] - self.c0 + math.pi) % (2 * math.pi) - math.pi
        g0 = np.exp(-d0**2 / self.s0)
        g1 = np.exp(-((x[1] - self.c1) ** 2) / self.s1)
        return np.outer(g0, g1).ravel()


def reference_cacla(steps: int, seed: int = 0) -> float:
    """Lane-steps per second of the plain implementation (one lane)."""
    rng = np.random.default_rng(seed)
    net = NumpyRBF()
    critic = np.zeros(34 * 31)
    mean_act = np.mean([net.features(np.array([t, v])).sum() for t in np.linspace(-3, 3, 20) for v in np.linspace(-3, 3, 20)])
    actor = np.full(34 * 31, 0.5 * reference.U_MAX / mean_act)
    x = np.array([-math.pi, 0.0])
    start = time.perf_counter()
    for _ in range(steps):
        phi = net.features(x)
        a = float(actor @ phi + 0.1 * rng.standard_normal())
        w = float(np.clip(a if np.isfinite(a) else reference.U_MAX, 0.05 * reference.U_MAX, 2 * reference.U_MAX))
        x_next, hit = reference.integrate_interval(x, w)
        x_next = np.array([reference.wrap(x_next[0]), x_next[1]])
        v_next = 0.0 if hit is not None else float(critic @ net.features(x_next))
        delta = -1.0 + 0.5 * v_next - float(critic @ phi)
        critic += 0.3 * delta * phi
        if delta > 0:
            actor += 0.1 * (w - actor @ phi) * phi
        x = np.array([-math.pi, 0.0]) if hit is not None else x_next
    return steps / (time.perf_counter() - start)


def ours(runs: int, trials: int, integrator: str, algorithm: str = "cacla", fast: bool = True) -> tuple[float, float]:
    """``(lane-steps/s, seconds)`` of the real training loop, after a warm-up (compilation).

    ``integrator``: ``native`` (the C interval, the shipped configs' choice), ``compiled``
    (torch RK4 chunks under ``torch.compile``), ``eager``, or ``dopri5-matlab`` (the adaptive
    Dormand-Prince at MATLAB's ode45 defaults). ``fast=False`` runs the plain path
    (every action through the policy modules, the loss computing its own features, TorchRL's
    ``env.step``): the same records, bitwise.
    """
    cfg = ExperimentConfig(name="bench", algorithm=algorithm, runs=runs, trials=trials, seed=0, checkpoint_every=10**6)
    if integrator == "dopri5-matlab":  # MATLAB's ode45 defaults, the adaptive torch Dormand-Prince
        cfg.integrator = IntegratorConfig(method="dopri5", rtol=1e-3, atol=1e-6)
    else:
        cfg.integrator = dataclasses.replace(cfg.integrator, method="rk4", substeps=40, chunk=10,
                                             compile=integrator == "compiled", native=integrator == "native")
    train(dataclasses.replace(cfg, trials=2), progress=False, fast=fast)  # warm-up / compile
    result = train(cfg, progress=False, fast=fast)
    return result.lane_steps / result.seconds, result.seconds


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--runs", type=int, default=20)
    parser.add_argument("--trials", type=int, default=30)
    parser.add_argument("--ref-steps", type=int, default=300)
    parser.add_argument("--threads", type=int, default=1)
    parser.add_argument("--integrator", choices=("native", "compiled", "eager", "dopri5-matlab"), default="native",
                        help="native: the C RK4 interval; compiled/eager: torch RK4; dopri5-matlab: rtol 1e-3, atol 1e-6")
    parser.add_argument("--compare-compiled", action="store_true",
                        help="also time the torch.compile'd RK4 chunks (a cold compile takes minutes)")
    args = parser.parse_args()
    torch.set_num_threads(args.threads)
    ref = reference_cacla(args.ref_steps)
    try:
        import numba_cacla
    except ImportError:  # the bench extra is not installed
        numba_rate = numba_first = None
    else:
        numba_rate, numba_first = numba_cacla.lane_steps_per_second()
    rate, seconds = ours(args.runs, args.trials, args.integrator)
    plain_rate, plain_seconds = ours(args.runs, args.trials, args.integrator, fast=False)
    print(f"reference (1 lane, scipy solve_ivp per interval, numpy RBF): {ref:10.1f} lane-steps/s")
    print(f"safe_rl   ({args.runs} lanes, rk4x40 {args.integrator}, {args.threads} thread): {rate:10.1f} lane-steps/s  "
          f"({seconds:.1f} s for {args.runs}x{args.trials} trials)")
    print(f"  same, plain path (policy modules, loss features, TorchRL env.step): {plain_rate:10.1f} lane-steps/s  "
          f"({plain_seconds:.1f} s)")
    if args.compare_compiled and args.integrator != "compiled":
        comp_rate, comp_seconds = ours(args.runs, args.trials, "compiled")
        print(f"  same, torch.compile'd RK4 chunks instead: {comp_rate:10.1f} lane-steps/s  ({comp_seconds:.1f} s); "
              f"{args.integrator} {rate / comp_rate:.2f}x")
    if numba_rate is not None:
        print(f"numba one-lane loop (benchmarks/numba_cacla.py): {numba_rate:10.1f} lane-steps/s  "
              f"(first call {numba_first:.1f} s); safe_rl at {args.runs} lanes is {rate / numba_rate:.2f}x it per core")
    else:
        print("numba one-lane loop: not measured (pip install -e .[bench])")
    print(f"ratio: {rate / ref:.1f}x the reference; fast path {rate / plain_rate:.2f}x the plain path")


if __name__ == "__main__":
    main()
