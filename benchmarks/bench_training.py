"""Lane-steps per second of the whole training loop against a straightforward reference.

Ours: ``safe_rl.training.train`` (batched env + LyapunovConstraint transform + RBF networks +
CACLA loss module's update, the training step compiled as one graph) on ``--runs`` and on
``--wide-runs`` lanes, and the same step eager. Reference, written for this comparison: one run
at a time in a Python loop, ``scipy.integrate.solve_ivp`` (RK45) per 0.25 s interval on the same
feedback law, and a numpy RBF CACLA update. With the ``bench`` extra installed, also the
hand-written numba loops of ``benchmarks/numba_cacla.py`` (one run, the same features and
updates, compiled; the interval RK4 × 40, or Table 1's Dormand–Prince with the same tolerances,
goal location and CLF-aware step acceptance). All are measured in the same process; the ratios
are printed (per core: ours runs on one thread, as each numba loop does).

    python benchmarks/bench_training.py [--runs 20] [--wide-runs 200] [--trials 30] [--integrator native|torch|dopri5]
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


def ours(runs: int, trials: int, integrator: str, compile_step: bool = True,
         algorithm: str = "cacla") -> tuple[float, float, float]:
    """``(lane-steps/s, seconds, first-call seconds)`` of the real training loop.

    ``integrator``: ``native`` (the C interval, the shipped configs' choice), ``torch`` (the
    pendulum's torch RK4 in compiled column-form chunks, no C; it runs between the compiled
    step's two graphs),
    or ``dopri5`` (the adaptive Dormand-Prince in C, rtol 1e-6, atol 1e-9). ``compile_step``: the training step as one ``torch.compile`` graph (the
    shipped configs) or eager. The first call (20 steps of the same run: compilation, kernel
    build) is timed separately.
    """
    cfg = ExperimentConfig(name="bench", algorithm=algorithm, runs=runs, trials=trials, seed=0, checkpoint_every=10**6,
                           compile=compile_step)
    if integrator == "dopri5":  # the adaptive Dormand-Prince, in C
        cfg.integrator = IntegratorConfig(method="dopri5", rtol=1e-6, atol=1e-9, native=True)
    else:
        cfg.integrator = IntegratorConfig(method="rk4", substeps=40, chunk=10, native=integrator == "native",
                                          compile=integrator == "torch")  # torch: its compiled column-form chunks
    start = time.perf_counter()
    # first call: compile / build, with the same config (the compiled step bakes in the trial count)
    train(cfg, progress=False, max_env_steps=20)
    first = time.perf_counter() - start
    result = train(cfg, progress=False)
    return result.lane_steps / result.seconds, result.seconds, first


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--runs", type=int, default=20)
    parser.add_argument("--wide-runs", type=int, default=200, help="the second, wide lane count (0: skip)")
    parser.add_argument("--trials", type=int, default=30)
    parser.add_argument("--ref-steps", type=int, default=300)
    parser.add_argument("--threads", type=int, default=1)
    parser.add_argument("--integrator", choices=("native", "torch", "dopri5"), default="native",
                        help="native: the C RK4 interval; torch: the torch RK4 (no C); dopri5: the C Dormand-Prince, "
                             "rtol 1e-6")
    parser.add_argument("--no-eager", action="store_true", help="skip the eager-step row")
    args = parser.parse_args()
    torch.set_num_threads(args.threads)
    ref = reference_cacla(args.ref_steps)
    print(f"reference (1 lane, scipy solve_ivp per interval, numpy RBF): {ref:10.1f} lane-steps/s")
    rivals = {}
    try:
        import numba_cacla
    except ImportError:  # the bench extra is not installed
        print("numba one-lane loops: not measured (pip install -e .[bench])")
    else:
        for name, dopri5 in (("rk4x40", False), ("dopri5", True)):
            rivals[name], first = numba_cacla.lane_steps_per_second(dopri5=dopri5)
            print(f"numba one-lane loop, {name} (benchmarks/numba_cacla.py):     {rivals[name]:10.1f} lane-steps/s  "
                  f"(first call {first:.1f} s)")
    label = {"native": "rk4x40 native", "torch": "rk4x40 torch, no C", "dopri5": "dopri5 native"}[args.integrator]
    lanes = [args.runs] + ([args.wide_runs] if args.wide_runs else [])
    for n in lanes:
        rate, seconds, first = ours(n, args.trials, args.integrator)
        vs_numba = "".join(f"; {rate / r:.2f}x numba {name}" for name, r in rivals.items())
        print(f"safe_rl {n:4d} lanes, {label}, compiled step: {rate:10.1f} lane-steps/s  "
              f"({seconds:.1f} s for {n}x{args.trials} trials; first call {first:.1f} s)  "
              f"{rate / ref:.1f}x the reference{vs_numba}")
    if not args.no_eager:
        rate, seconds, first = ours(args.runs, args.trials, args.integrator, compile_step=False)
        print(f"safe_rl {args.runs:4d} lanes, {label}, eager step:    {rate:10.1f} lane-steps/s  "
              f"({seconds:.1f} s; first call {first:.1f} s)  {rate / ref:.1f}x the reference")
    print(f"({args.threads} thread{'s' if args.threads > 1 else ''}; lane-steps/s = decisions of 0.25 s per second "
          "of wall time)")


if __name__ == "__main__":
    main()
